# SPDX-License-Identifier: MIT
"""The host with a rig key: forged, replayed, stale-epoch and mistimed packets never reach a
pose or a camera's figures; a restarted edge is let in; answers are signed."""

from __future__ import annotations

import logging

import pytest
from helpers import wait_until

from hal import auth, wire
from hal.clock import ClockModel, FakeClock
from hal.errors import ConfigError
from hal.link import SignedSender, open_receiver, open_sender
from host.receiver import MAX_GAP, Receiver, listen_key
from tests.test_receiver import CAMS, P, T0, arrival, pkt

KEY = auth.RigKey(bytes(range(32)), "test key")
OTHER = auth.RigKey(bytes(range(1, 33)), "other key")
EPOCH = 0x5000_0000


class Replies:
    """A receiver link that only records what the host sends back."""

    def __init__(self) -> None:
        self.sent: list[tuple[bytes, str]] = []

    def send_to(self, data: bytes, source: str) -> bool:
        self.sent.append((data, source))
        return True

    def close(self) -> None:
        pass


def legit(cam: int, k: int, epoch: int = EPOCH, **kw) -> wire.BlobPacket:
    p = pkt(cam, k, **kw)
    return wire.BlobPacket(**{**p.__dict__, "counter": (epoch << 32) | k})


def signed(p: wire.BlobPacket, key: auth.RigKey = KEY) -> bytes:
    return wire.sign(wire.encode(p), key)


def receiver(key=KEY) -> Receiver:
    return Receiver(Replies(), CAMS, clock=FakeClock(T0), key=key)


def source(cam: int) -> str:
    return f"10.0.0.{cam + 1}:40000"


def test_spoofed_packets_under_live_ids_never_reach_a_group_or_the_counters():
    """The attack measured before the key: our own encoder's packets under each live camera's id,
    1 ms after each frame instant with a huge counter, won 94 % of the groups."""
    r = receiver()
    groups, spoofs = [], 0
    for k in range(60):
        for c in CAMS:
            p = legit(c, k)
            t = arrival(p)
            evil = wire.BlobPacket(**{**p.__dict__, "counter": 2 ** 64 - 1 - k, "t_capture_ns": p.t_capture_ns + 1_000_000,
                                      "blobs": (wire.Blob(0, wire.Status.TRACKED, 9999.0, 9999.0, 999, 999),)})
            # unsigned, signed with another rig's key, and a made-up tag under our key id
            forged = bytearray(wire.sign(wire.encode(evil), KEY))
            forged[-3] ^= 0x55
            for data in (wire.encode(evil), wire.sign(wire.encode(evil), OTHER), bytes(forged)):
                groups += r.handle(data, t + 1_000_000 - 1, "10.0.0.66:5005")
                spoofs += 1
            groups += r.handle(signed(p), t, source(c))
    groups += r.poll(T0 + 61 * P + P)
    s = r.stats()
    accepted_spoofs = sum(1 for g in groups for q in g.packets.values() if q.blobs[0].x_px == 9999.0)
    assert accepted_spoofs == 0
    assert len(groups) >= 59 and all(g.complete for g in groups[:59])
    assert s.auth_failed == {"unsigned": 60 * 3, "wrong key": 60 * 3, "bad tag": 60 * 3}
    assert s.auth_failed_by_source == {"10.0.0.66:5005": spoofs}
    for c in s.cameras:
        assert (c.received, c.lost, c.duplicates, c.restarts, c.malformed) == (60, 0, 0, 0, 0)
        assert c.last_counter == (EPOCH << 32) | 59


def test_replayed_packets_are_refused_and_a_restarted_edge_is_let_in():
    r = receiver()
    recorded = []
    for k in range(20):
        for c in CAMS:
            p = legit(c, k)
            recorded.append((signed(p), arrival(p), c))
            r.handle(*recorded[-1][:2], source(c))
    before = r.stats()
    # The same bytes again, as an attacker who recorded them would send them (now and at once).
    for data, t, c in recorded:
        assert r.handle(data, arrival(pkt(c, 20)), "10.0.0.66:5005") == []
    after = r.stats()
    for c0, c1 in zip(before.cameras, after.cameras):
        assert c1.received == c0.received == 20 and c1.lost == 0
        assert c1.duplicates == 20   # refused by the counter window
    # The edges restart: a newer epoch, counters from 0 again, accepted as a restart.
    new = EPOCH + 100
    got = []
    for k in range(20, 30):
        for c in CAMS:
            p = legit(c, k, epoch=new, counter=None)
            p = wire.BlobPacket(**{**p.__dict__, "counter": (new << 32) | (k - 20)})
            got += r.handle(signed(p), arrival(p), source(c))
    s = r.stats()
    assert all(c.restarts == 1 and c.received == 30 and c.lost == 0 for c in s.cameras)
    assert sum(len(g.packets) for g in got) >= 27
    # The old run's packets, even with times that would fit now (signed when recorded): stale.
    for c in CAMS:
        p = legit(c, 31)   # epoch EPOCH, older than `new`
        r.handle(signed(p), arrival(p), "10.0.0.66:5005")
    assert all(c.stale_epoch == 1 and c.received == 30 for c in r.stats().cameras)


def test_mistimed_and_jumping_counters_do_not_move_the_loss_figures(caplog):
    """Without a key (loopback): a packet dropped for its time leaves the counters alone, and a
    counter of 2^64-1 is a jump, not 2^64 lost packets; the warnings are a few lines, not one per packet."""
    r = receiver(key=None)
    for k in range(5):
        for c in CAMS:
            p = legit(c, k)
            r.handle(wire.encode(p), arrival(p), source(c))
    caplog.set_level(logging.INFO, logger="host.receiver")
    for j in range(500):   # far in the future: bad time
        p = legit(0, 5 + j)
        p = wire.BlobPacket(**{**p.__dict__, "counter": 2 ** 64 - 1, "t_capture_ns": p.t_capture_ns + 3_600_000_000_000})
        r.handle(wire.encode(p), arrival(legit(0, 5)), "10.0.0.66:5005")
    s = r.stats().camera(0)
    assert (s.received, s.lost, s.bad_time, s.last_counter) == (5, 0, 500, (EPOCH << 32) | 4)
    assert r.stats().summary().count("loss 0.0%") == 1
    p = legit(0, 6)
    p = wire.BlobPacket(**{**p.__dict__, "counter": 2 ** 64 - 1})
    r.handle(wire.encode(p), arrival(p), source(0))
    s = r.stats().camera(0)
    # Its high half is an epoch half the 2^32 circle behind this edge's: an earlier run, refused.
    assert (s.received, s.lost, s.stale_epoch, s.restarts) == (5, 0, 1, 0)
    p = wire.BlobPacket(**{**legit(0, 8).__dict__, "counter": (EPOCH << 32) | (2 * MAX_GAP + 100)})
    r.handle(wire.encode(p), arrival(p), source(0))
    s = r.stats().camera(0)
    assert (s.received, s.lost, s.counter_jumps) == (6, 0, 1)
    lines = [rec for rec in caplog.records if "camera 0" in rec.getMessage()]
    assert len(lines) <= 4, [rec.getMessage() for rec in lines]


def test_a_replayed_clock_sync_request_is_not_answered_and_changes_no_clock():
    r = receiver()
    good = wire.SyncRequest(0, EPOCH, 5, T0, ClockModel(offset_ns=1_000, state=1, samples=4))
    data = wire.sign(wire.encode_message(good), KEY)
    r.handle(data, T0, source(0))
    assert len(r.link.sent) == 1
    reply = r.link.sent[0][0]
    wire.verify(reply, KEY)   # the answer is signed
    assert wire.decode_message(reply).exchange == 5
    r.handle(data, T0 + P, "10.0.0.66:5005")                               # the same request again
    old = wire.SyncRequest(0, EPOCH - 7, 9, T0, ClockModel(offset_ns=-9_000_000, state=1, samples=4))
    r.handle(wire.sign(wire.encode_message(old), KEY), T0 + 2 * P, "10.0.0.66:5005")   # an earlier run's
    assert len(r.link.sent) == 1
    assert r.assembler.clock(0).offset_ns == 1_000
    s = r.stats().camera(0)
    assert s.sync_requests == 1 and s.stale_epoch == 1


def test_the_edge_takes_only_signed_answers():
    with open_receiver("mem://auth-edge") as host_side, open_sender("mem://auth-edge") as raw:
        edge = SignedSender(raw, KEY)
        assert edge.send(wire.encode(legit(0, 0)))
        data, _, src = host_side.recv_from(1.0)
        wire.verify(data, KEY)
        reply = wire.encode_message(wire.Correction(0, EPOCH, 1, swap_hands=True))
        host_side.send_to(reply, src)                       # unsigned: dropped
        host_side.send_to(wire.sign(reply, OTHER), src)     # another rig's: dropped
        host_side.send_to(wire.sign(reply, KEY), src)
        got = [edge.recv(1.0) for _ in range(3)]
        assert got[0] is None and got[1] is None and wire.decode_message(got[2][0]).swap_hands
        assert edge.auth_failed == {"unsigned": 1, "wrong key": 1}


def test_without_a_key_the_host_listens_only_on_loopback_unless_told(tmp_path, caplog):
    assert listen_key("udp://127.0.0.1:5005", None, False) is None
    assert listen_key("udp://[::1]:5005", None, False) is None
    assert listen_key("mem://x", None, False) is None
    with pytest.raises(ConfigError, match="--listen udp://0.0.0.0:5005: beyond loopback.*key new.*--insecure"):
        listen_key("udp://0.0.0.0:5005", None, False)
    caplog.set_level(logging.WARNING)
    assert listen_key("udp://0.0.0.0:5005", None, True) is None
    assert "--insecure" in caplog.text
    path = tmp_path / "rig.key"
    made = auth.make(path)
    assert listen_key("udp://0.0.0.0:5005", path, False).secret == made.secret


def test_over_real_udp_only_the_signed_edge_gets_through():
    clock = FakeClock(T0)
    with Receiver.open("udp://127.0.0.1:0", CAMS, clock=clock, key=KEY) as r:
        port = r.address[1]
        with SignedSender(open_sender(f"udp://127.0.0.1:{port}"), KEY) as edge, \
                open_sender(f"udp://127.0.0.1:{port}") as attacker:
            for k in range(10):
                assert edge.send(wire.encode(legit(0, k)))
                assert attacker.send(wire.encode(legit(0, 1000 + k)))
            handled = 0
            while handled < 20:
                got = r._recv(2.0)
                assert got is not None, "a datagram sent on loopback did not arrive"
                r.handle(*got)
                handled += 1
        s = r.stats()
        assert s.auth_failed == {"unsigned": 10} and s.camera(0).received == 10


def test_a_flood_of_junk_and_forgeries_is_refused_cheaply_and_the_cameras_stay_alive():
    """Through the real socket and receiver thread: junk the kernel filter drops, forgeries the
    key refuses, and the camera's packets among them, every one of which gets through."""
    import random

    from hal.clock import SystemClock

    clock = SystemClock()
    rng = random.Random(5)
    with Receiver.open("udp://127.0.0.1:0", (0,), clock=clock, key=KEY) as r:
        r.start()
        port = r.address[1]
        with SignedSender(open_sender(f"udp://127.0.0.1:{port}"), KEY) as edge, \
                open_sender(f"udp://127.0.0.1:{port}") as attacker:
            forged = bytearray(wire.sign(wire.encode(legit(0, 0)), KEY))
            forged[-1] ^= 1
            sent = 0
            for burst in range(20):
                t = clock.now_ns()
                p = wire.BlobPacket(**{**legit(0, burst).__dict__, "t_capture_ns": t})
                for _ in range(150):
                    attacker.send(rng.randbytes(rng.randint(1, 900)).replace(b"BLBC", b"blbc"))
                    attacker.send(bytes(forged))
                edge.send(wire.encode(p))
                sent += 301
                # Wait (not sleep) until the receiver has seen this burst's forgeries, so a small
                # socket buffer on another machine is never what is being measured.
                wait_until(lambda n=150 * (burst + 1): sum(r.stats().auth_failed.values()) >= n,
                           f"the receiver to see burst {burst}'s forgeries", interval_s=0.001)
            wait_until(lambda: r.stats().camera(0).received >= 20, "the 20 legitimate packets", interval_s=0.001)
        s = r.stats()
    assert s.auth_failed == {"bad tag": 3000}
    assert s.kernel_dropped >= 3000 and s.malformed == 0          # junk never reached Python
    assert s.camera(0).received == 20 and s.camera(0).deaths == 0 and s.camera(0).lost == 0

# SPDX-License-Identifier: MIT
"""Datagram links: UDP on loopback and the in-process mem:// pair."""

from __future__ import annotations

import socket
import threading

import pytest

from hal.clock import FakeClock
from hal.errors import BadURL, DeviceError
from hal.link import open_receiver, open_sender


def test_udp_loopback_delivers_datagrams_with_arrival_times():
    clock = FakeClock(5_000)
    with open_receiver("udp://127.0.0.1:0?filter=0", clock=clock) as rx:   # raw bytes: no blobcap filter
        host, port = rx.address
        with open_sender(f"udp://127.0.0.1:{port}") as tx:
            for i in range(20):
                assert tx.send(bytes([i]) * 100)
            got = [rx.recv(timeout_s=1.0) for _ in range(20)]
        assert [g[0][0] for g in got] == list(range(20))
        assert all(t == 5_000 for _, t in got)
        assert rx.recv(timeout_s=0.01) is None
        assert tx.stats.sent == 20 and rx.stats.received == 20


def test_recv_from_names_the_sender():
    clock = FakeClock(7)
    with open_receiver("udp://127.0.0.1:0?filter=0", clock=clock) as rx, open_sender(f"udp://127.0.0.1:{rx.address[1]}") as tx:
        tx.send(b"hello")
        data, t_ns, source = rx.recv_from(timeout_s=1.0)
        assert (data, t_ns) == (b"hello", 7)
        host, port = source.rsplit(":", 1)
        assert host == "127.0.0.1" and int(port) > 0
        assert rx.recv_from(timeout_s=0.01) is None
    with open_receiver("mem://t-from") as rx, open_sender("mem://t-from") as tx:
        tx.send(b"x")
        assert rx.recv_from(0.0)[::2] == (b"x", tx.source)
        assert tx.source.startswith("mem://t-from#")


def test_unreachable_host_port_is_counted_not_raised():
    # A port nobody listens on: the connected socket learns ECONNREFUSED from ICMP.
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with open_sender(f"udp://127.0.0.1:{port}") as tx:
        results = [tx.send(b"x" * 50) for _ in range(50)]
    assert not all(results)
    assert tx.errors >= 1 and tx.errors + tx.stats.sent == 50


def test_mem_link_is_bounded_and_drops_the_oldest():
    with open_receiver("mem://t1?depth=3") as rx, open_sender("mem://t1?depth=3") as tx:
        for i in range(5):
            tx.send(bytes([i]))
        assert [rx.recv(0.0)[0][0] for _ in range(3)] == [2, 3, 4]
        assert rx.stats.dropped == 2
        assert rx.recv(0.0) is None


def test_mem_recv_wakes_on_send():
    with open_receiver("mem://t2") as rx, open_sender("mem://t2") as tx:
        timer = threading.Timer(0.05, lambda: tx.send(b"late"))
        timer.start()
        got = rx.recv(timeout_s=2.0)
        timer.join()
    assert got is not None and got[0] == b"late"


@pytest.mark.parametrize("url, why", [
    ("tcp://x:1", "unknown scheme tcp://"),
    ("udp://localhost", "expected udp://HOST:PORT"),
    ("udp://localhost:99999", "expected udp://HOST:PORT"),
    ("udp://localhost:0", "needs the host's port"),
    ("udp://localhost:5005?rcvbuf=1", "unknown option 'rcvbuf'"),
])
def test_bad_sender_urls(url, why):
    with pytest.raises(BadURL, match=why):
        open_sender(url)


def test_unresolvable_host_names_the_url():
    with pytest.raises(DeviceError, match="udp://no-such-host.invalid:5005: cannot resolve"):
        open_sender("udp://no-such-host.invalid:5005")


def test_port_in_use_says_so():
    with open_receiver("udp://127.0.0.1:0") as rx:
        port = rx.address[1]
        with pytest.raises(DeviceError, match="cannot listen on 127.0.0.1"):
            open_receiver(f"udp://127.0.0.1:{port}")


def test_udp_is_two_way_the_host_answers_the_sender_it_heard():
    host_clock, edge_clock = FakeClock(1_000), FakeClock(2_000)
    with open_receiver("udp://127.0.0.1:0?filter=0", clock=host_clock) as rx, \
            open_sender(f"udp://127.0.0.1:{rx.address[1]}", clock=edge_clock) as tx, \
            open_sender(f"udp://127.0.0.1:{rx.address[1]}") as other:
        assert tx.two_way
        tx.send(b"ping")
        other.send(b"other")
        got = {rx.recv_from(1.0)[0]: rx for _ in range(2)}
        assert set(got) == {b"ping", b"other"}
        tx.send(b"again")
        data, _, source = rx.recv_from(1.0)
        assert data == b"again"
        assert rx.send_to(b"pong", source)
        assert tx.recv(1.0) == (b"pong", 2_000)      # stamped with the sender's clock
        assert other.recv(0.01) is None               # only the one that asked gets the answer
        assert not rx.send_to(b"x", "not an address")
        assert rx.stats.errors == 1


def test_a_sender_whose_host_is_gone_receives_nothing_and_does_not_raise():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    with open_sender(f"udp://127.0.0.1:{port}") as tx:
        tx.send(b"x")
        assert tx.recv(0.05) is None   # the ICMP error is consumed, not raised
        assert tx.recv(0.0) is None


def test_mem_link_is_two_way_per_sender():
    with open_receiver("mem://t-two") as rx, open_sender("mem://t-two") as a, open_sender("mem://t-two") as b:
        a.send(b"from a")
        b.send(b"from b")
        (d1, _, s1), (d2, _, s2) = rx.recv_from(0.0), rx.recv_from(0.0)
        assert (d1, d2) == (b"from a", b"from b") and s1 != s2
        assert rx.send_to(b"to b", s2)
        assert b.recv(0.0)[0] == b"to b" and a.recv(0.0) is None
        assert not rx.send_to(b"x", "mem://nobody#9")


def test_file_link_logs_every_datagram_in_order(tmp_path):
    from hal.packetlog import read_log

    path = tmp_path / "cam0.bclog"
    clock = FakeClock(10)
    with open_sender(f"file://{path}", clock=clock) as tx:
        assert not tx.two_way
        for i in range(500):
            clock.advance(1_000)
            assert tx.send(bytes([i % 256]) * 40)
    log = read_log(path)
    assert [r.data[0] for r in log.records] == [i % 256 for i in range(500)]
    assert [r.t_ns for r in log.records] == [10 + 1_000 * (i + 1) for i in range(500)]
    assert {r.source for r in log.records} == {"file"}


def test_file_link_to_an_unwritable_place_is_one_clear_error(tmp_path):
    from hal.errors import ConfigError

    with pytest.raises(ConfigError, match="cannot write"):
        open_sender(f"file://{tmp_path}/no/such/dir/x.bclog")


def test_the_kernel_filter_keeps_blobcap_messages_and_drops_the_rest_counting_them():
    with open_receiver("udp://127.0.0.1:0") as rx, open_sender(f"udp://127.0.0.1:{rx.address[1]}") as tx:
        assert rx.filtered
        junk = [b"", b"x", b"garbage" * 50, b"BLBC\x02other version", b"BLB"]
        for data in junk:
            tx.send(data)
        tx.send(b"BLBC\x01 starts like a message")   # kept: decoding is the host's job
        got = rx.recv_from(5.0)
        assert got is not None and got[0] == b"BLBC\x01 starts like a message"
        assert rx.recv_from(0.0) is None
        assert rx.kernel_dropped == len(junk)

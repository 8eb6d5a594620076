# SPDX-License-Identifier: MIT
"""The impairment relay: seeded fates at their rates, a relay that forwards both ways, and the
demo through a lossy network (pose rate, loss counted, nothing crashing)."""

from __future__ import annotations

import random
import socket

import pytest

from hal.errors import ConfigError
from hal.impair import ImpairConfig, Relay, fates, parse_spec


def test_fates_are_seeded_and_keep_their_rates():
    config = ImpairConfig(loss=0.3, duplicate=0.05, reorder=0.05, corrupt=0.02, delay_ms=2.0, jitter_ms=1.0)
    data = bytes(range(200))

    def run(seed):
        rng = random.Random(seed)
        return [fates(data, rng, config, 1_000_000_000) for _ in range(20_000)]

    a, b = run(7), run(7)
    assert a == b and a != run(8)
    lost = sum(1 for f in a if not f) / len(a)
    dup = sum(1 for f in a if len(f) == 2) / sum(1 for f in a if f)
    late = sum(1 for f in a if f and f[0][0] >= 1_000_000_000 + 20_000_000) / sum(1 for f in a if f)
    bad = [c for f in a for _, c in f if c != data]
    assert 0.28 < lost < 0.32 and 0.04 < dup < 0.06 and 0.04 < late < 0.06
    assert 0.015 < len(bad) / sum(len(f) for f in a) < 0.025
    assert all(sum(x != y for x, y in zip(c, data)) == 1 for c in bad)   # one byte flipped
    sent_at = [t for f in a for t, _ in f if t < 1_000_000_000 + 20_000_000]
    assert min(sent_at) >= 1_001_000_000 and max(sent_at) <= 1_003_500_000   # 2 ± 1 ms (+ the duplicate's gap)


def test_no_impairment_sends_everything_at_once():
    rng = random.Random(1)
    assert all(fates(b"x" * 10, rng, ImpairConfig(), 5) == [(5, b"x" * 10)] for _ in range(100))


def test_bad_settings_are_one_line_errors():
    with pytest.raises(ConfigError, match="loss = 1.5: a probability"):
        ImpairConfig(loss=1.5)
    with pytest.raises(ConfigError, match="'lose=0.1': expected KEY=VALUE"):
        parse_spec("lose=0.1")
    with pytest.raises(ConfigError, match="'loss=much': 'much' is not a number"):
        parse_spec("loss=much")
    assert parse_spec("loss=0.1, duplicate=0.05,reorder_ms=30,seed=3") == ImpairConfig(
        loss=0.1, duplicate=0.05, reorder_ms=30.0, seed=3)


def _udp_server():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(10.0)
    return s


@pytest.mark.parametrize("loss", [0.0, 1.0])
def test_the_relay_forwards_both_ways_per_client(loss):
    server = _udp_server()
    with Relay("udp://127.0.0.1:0", f"udp://127.0.0.1:{server.getsockname()[1]}",
               ImpairConfig(loss=loss, replies=False)).start() as relay:
        clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
        for c in clients:
            c.settimeout(10.0)
        for k, c in enumerate(clients):
            for j in range(5):
                c.sendto(bytes([k, j]), relay.address)
        if loss == 1.0:
            server.settimeout(0.3)
            with pytest.raises(socket.timeout):
                server.recvfrom(100)
            assert relay.counts["lost"] == 10
            return
        got = {}
        for _ in range(10):
            data, addr = server.recvfrom(100)
            got.setdefault(addr, []).append(data)
        assert len(got) == 2                                   # one upstream source per client
        for addr, items in got.items():
            assert items == sorted(items) and len(items) == 5
            server.sendto(b"reply to " + items[0][:1], addr)   # the answer goes back to its client
        for k, c in enumerate(clients):
            assert c.recvfrom(100)[0] == b"reply to " + bytes([k])


@pytest.mark.slow
def test_the_demo_through_ten_percent_loss_keeps_its_poses(tmp_path):
    from host.demo.run import DemoConfig, run_demo

    result = run_demo(DemoConfig(cameras=3, seconds=3, render=None, impair=ImpairConfig(loss=0.1, seed=4),
                                 workdir=tmp_path / "work"))
    r = result.report
    relay = r["impairment"]["relay"]
    assert relay["lost"] > 0 and r["packets"]["lost"] > 0
    # One view of three lost in a group still gives a pose: groups short of a view were fused
    # (how many poses 3 s give is the machine's load, not the loss).
    short = sum(v for k, v in r["views_per_pose"].items() if int(k) < 3)
    assert r["frames"] > 0 and short > 0 and r["error_mm"]["head"]["median"] < 30
